"""Experiment tables (`tdsg bench`): datasets × methods × seeds, resumable."""
