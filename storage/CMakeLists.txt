# Owned by the storage module; filled in by its owner.
