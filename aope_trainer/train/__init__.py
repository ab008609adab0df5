"""The training loop: collect with the current policies, write the bag, read it back, update, checkpoint, log."""
