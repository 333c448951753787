"""pinfactory device package."""
