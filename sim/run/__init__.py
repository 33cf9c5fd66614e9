"""Running a swarm: the scenario's run settings, robot hosts and their clocks, the launcher and its recorder,
the records between them, and the run's results."""
