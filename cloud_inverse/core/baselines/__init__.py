"""Methods the paper compares against, kept for the experiments (Reinhard colour transfer)."""
