"""Data: the scene-source contract and (later) the sequence dataset."""
