"""What learns, knowing nothing of files or games: the networks and their value heads, the agent's
act and update, the replay memory and its samplers, the optimizers and schedules."""
