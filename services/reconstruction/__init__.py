"""World substrate reconstructed from the one demo: camera poses, robot self-masks (and, later, the
background TSDF/mesh/splats and object tracks). Pure library: no job machinery, no I/O beyond reading
a bundle that the caller opened."""
