"""Enrolment: avatar and gamer databases, person-specific models, ATMs, profile files."""
