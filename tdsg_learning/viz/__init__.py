"""Figures: learning curves and tables (`plots`)."""
