# Owned by the protocol module; filled in by its owner.
