"""`atari-dqn sweep`: games x agents x seeds as Ray tasks (driver.py), and the run directories sent
through Ray where the nodes share no filesystem (runstore.py)."""
