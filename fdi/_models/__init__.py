"""Models: scaling, regressors, the RBF network, K-means centres and widths, RLS, the
dependent and independent NARX models, gradient training, the classifier, and saving."""
