"""Ground control station: depth, policy, pilot, trainer, evaluation."""
