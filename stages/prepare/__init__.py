"""Stage ``prepare``: turns a dataset sample into an image, a mask, a camera and (if known) meshes."""
