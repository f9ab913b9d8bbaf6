"""Road surface reconstruction as a meshgrid of flat Gaussian surfels, and BEV rendering."""
