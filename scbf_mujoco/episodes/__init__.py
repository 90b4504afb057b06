"""Episodes: the closed loop of one controller in the env (rollout), episodes in parallel (the
runner, and one task pool for other parallel work), the seed streams, evaluation on held-out
seeds, the figures of a set of episodes (one summary everywhere) and the timing fields."""
