"""Study 1, second half: a metric road cloud to measured potholes, heatmaps and tracks."""
