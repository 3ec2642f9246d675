"""Closed-loop evaluation of policies in the simulated house: the proof that the data trains a policy."""
