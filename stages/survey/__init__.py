"""Study 1, first half: a survey drive (video, frames, MCAP) to a metric dense road cloud."""
