"""The worker service: claims tasks, plays episodes, scores them with the archive."""
