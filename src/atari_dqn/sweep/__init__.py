"""`atari-dqn sweep`: games x agents x seeds as Ray tasks: the runs planned (plan.py), each run's task
(task.py), the driver (driver.py), and the run directories sent through Ray where the nodes share no
filesystem (runstore.py)."""
