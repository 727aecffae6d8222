"""nsres services: master, archive and worker, thin shells around ``common`` over Zenoh."""
