"""Persistence adapters: journal, snapshots, session directory."""
