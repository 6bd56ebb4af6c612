"""Gymnasium environments, rewards, two-phase PPO training, evaluation, sweeps and plots."""
