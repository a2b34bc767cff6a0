"""Ingest: UDP, Zenoh and HTTP all feed one validated pipeline."""
