"""How solvers are compared: scenarios, closed-loop episodes, the runner, the store and the CLI."""
