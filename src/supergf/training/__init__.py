"""Training SuperGF heads (paper Sec. 3.4): frozen frontend, cached features, AP loss on soft labels."""
