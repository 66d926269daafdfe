"""coplanar peer: the AR device process — localization, plane estimation, coordination, rendering."""
