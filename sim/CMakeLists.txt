# Owned by the sim module; filled in by its owner.
