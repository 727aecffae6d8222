"""The zenoh router service (nsres router)."""
