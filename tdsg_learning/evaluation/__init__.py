"""Evaluation: rollouts and success statistics (`evaluate`), failure analysis (`diagnose`)."""
