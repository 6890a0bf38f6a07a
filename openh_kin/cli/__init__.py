"""Command-line entry points: ``openh-kin``, ``openh-sync``, ``openh-split``."""
