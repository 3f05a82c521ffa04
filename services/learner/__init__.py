"""The online learner service."""
