"""Foxglove JSON schemas (published definitions, see README.md), shipped as package data."""
