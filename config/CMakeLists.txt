# Owned by the config module; filled in by its owner.
