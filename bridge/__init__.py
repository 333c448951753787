"""pinfactory bridge package."""
