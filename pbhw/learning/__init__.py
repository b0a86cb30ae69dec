"""Learning: demonstrations and imitation, REPS and SAC, skill refinement and training, the time
and state blend trainers, baseline-2 and no-blend training, training episodes and curves."""
