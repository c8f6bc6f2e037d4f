# Owned by the bench module; filled in by its owner.
