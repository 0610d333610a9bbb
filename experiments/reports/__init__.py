"""Each suite's tables and figures, drawn from the CSVs its campaign committed (no training)."""
