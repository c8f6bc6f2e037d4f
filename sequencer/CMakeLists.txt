# Owned by the sequencer module; filled in by its owner.
