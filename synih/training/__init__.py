"""Training loops (policy; NVS training lives beside it)."""
