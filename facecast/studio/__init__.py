"""The synthetic face studio: heads, expressions, avatars, camera rigs, scenes, datasets."""
