# Owned by the daemon module; filled in by its owner.
