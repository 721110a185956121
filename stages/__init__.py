"""roadhealth stages."""
