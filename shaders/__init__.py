"""pinfactory shaders package."""
