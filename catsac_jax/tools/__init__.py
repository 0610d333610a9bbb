"""Tools on top of the algorithm and of finished runs: the self-contained HTML viewer and the
Swiss Roll maze experiment (paper Sec. 5.2)."""
