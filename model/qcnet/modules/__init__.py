"""QCNet's encoder and decoder modules."""
