"""Parameter fitting: the data, the parameter names, the rollout and its Jacobian, the
least-squares problem, the result with its uncertainty, and `fit_parameters`."""
