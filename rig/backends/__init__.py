"""Camera backends behind one interface (base.py), registered by name (registry.py)."""
