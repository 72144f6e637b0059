"""Ingest adapters: each turns one kind of input into frames for the hub."""
