"""razor-view's parts: the scene logged to rerun, where it goes, and the live worker."""
