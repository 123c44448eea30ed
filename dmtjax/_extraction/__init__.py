"""Stages 1-3: densities to labels, labels to simplices, active simplices to the dual mesh."""
