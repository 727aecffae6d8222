"""nsres core: NSR-ES with KNN and LID novelty, free of any transport (no zenoh here)."""
