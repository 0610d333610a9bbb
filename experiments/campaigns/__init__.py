"""The campaign engine (campaign.py) and its run lists, one module per campaign."""
