"""Public datasets as toolkit recordings."""
