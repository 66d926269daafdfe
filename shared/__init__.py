"""Pure geometry, wire protocol, datasets, metrics, recording and networking shared by every coplanar process."""
