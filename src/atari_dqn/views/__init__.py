"""What a run shows, read from its directory: plots, the HTML report, and inspect's per-step Q."""
