"""pinfactory firmware package."""
