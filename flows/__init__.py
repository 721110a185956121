"""roadhealth flows."""
