"""Schema files shipped with the recorder."""
