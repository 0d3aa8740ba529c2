"""Matching local features between images."""
