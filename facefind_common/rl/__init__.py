"""Learning extras: state augmentation (augment.py) and the shipped pretrained weights (pretrained.py)."""
