"""Learned models, one readable file each; their trained weights ship in onepose/weights."""
