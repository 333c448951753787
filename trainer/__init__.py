"""pinfactory trainer package."""
