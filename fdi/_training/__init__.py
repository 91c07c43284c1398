"""Training a whole detector: the configuration and its data roles, the scenario plans, the
independent model, the bands and the classifier, and `train_detector` that runs them."""
