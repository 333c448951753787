"""pinfactory trainer package."""

from trainer import moved_modules

moved_modules.install()
