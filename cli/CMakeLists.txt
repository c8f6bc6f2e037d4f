# Owned by the cli module; filled in by its owner.
