"""A Zenoh session in router mode: the local stand-in for zenohd (design.md §4)."""
