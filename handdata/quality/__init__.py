"""Checks of data: a dataset against its manifest (validate), EpicHands built and audited."""
