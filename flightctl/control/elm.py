"""Extreme learning machine basis mu(x) of eq 23: fixed random hidden layer, only W adapts.

docs/paper_corrections.md: 20 sigmoid hidden units, input weights and biases U(-1, 1) from a seeded generator,
inputs normalised by a per-input scale so that each lies roughly in [-1, 1].
"""
from __future__ import annotations

import numpy as np
from scipy.special import expit


class ExtremeLearningMachine:
    """mu(x) = sigmoid(U (x / scale) + b), U in R^{h x m}, b in R^h, fixed after construction."""

    def __init__(self, n_inputs: int, n_hidden: int, input_scale, seed: int = 0):
        if n_hidden < 1 or n_inputs < 1:
            raise ValueError("the network needs at least one input and one hidden unit")
        scale = np.asarray(input_scale, dtype=float)
        if scale.shape != (n_inputs,) or not np.all(np.isfinite(scale)) or np.any(scale <= 0):
            raise ValueError(f"input_scale must be {n_inputs} finite positive numbers")
        rng = np.random.default_rng(seed)
        self.n_inputs = n_inputs
        self.n_hidden = n_hidden
        weights = rng.uniform(-1.0, 1.0, size=(n_hidden, n_inputs))
        self.bias = rng.uniform(-1.0, 1.0, size=n_hidden)
        self.input_weights = weights
        # fold the normalisation and the bias into one matrix once: a = [U / s, b] [x; 1]
        self._augmented_weights = np.hstack([weights / scale, self.bias[:, None]])
        self._augmented = np.ones(n_inputs + 1)

    def features(self, inputs) -> np.ndarray:
        """mu(x) in (0, 1)^h for an input vector of length m: one product and one logistic
        (scipy's expit, no overflow for any a), in place."""
        x = self._augmented
        x[:-1] = inputs                      # [x; 1], the buffer's last entry stays 1
        z = self._augmented_weights.dot(x)
        return expit(z, out=z)
