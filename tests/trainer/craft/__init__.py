"""Tests of trainer.lab.craft (ENV-CRAFT)."""
