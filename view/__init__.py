"""Live views: the room dashboard (`coplanar view`), a peer's AR view (`coplanar peer --view`), Foxglove live."""
