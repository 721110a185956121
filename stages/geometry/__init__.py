"""Geometry two pipelines share: MSAC plane fitting and rigid transforms."""
