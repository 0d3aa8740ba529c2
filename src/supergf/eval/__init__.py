"""Evaluation: place-recognition recall, pose recall, and the paper's tables on a rendered town."""
