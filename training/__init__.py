"""`python3 -m training ...` entry point package (the code is in training/l2v_training)."""
