"""The master service: runs Algorithm 1 and hands its tasks to workers over the bus."""
