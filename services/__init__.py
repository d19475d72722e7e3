"""The networked services: router, analyzer, renderer, demo."""
