"""The policy server: exported policy heads answering many devices at once."""
