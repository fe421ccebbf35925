"""Training TPNet and TSNet: the training loop and the losses."""
