"""roadhealth storage."""
