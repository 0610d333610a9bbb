"""One-off studies (Swiss Roll, sim-to-sim, the SBX baseline, the example curves, anchor drift)
and the mechanism study's danger analysis."""
