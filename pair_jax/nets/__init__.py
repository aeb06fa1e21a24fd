"""The networks: MLP actor and two-head critic with their action heads (factorised
categorical, Gaussian), the object-token transformer, the decision transformer, AWAC's
twin Q critics, and ``Actor`` (a policy as evaluation steps it). Flax modules and
their parameters only; nothing here trains.
"""
