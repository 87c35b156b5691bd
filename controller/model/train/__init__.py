"""Training, export and the torch models. Imports torch: only the train/export commands load it."""
