"""Catalogues of bad inputs: each case raises a library error naming the argument."""
