"""amorph module: the pure algorithms every engine shares, and the module's wire contract.

``module_node.core`` holds the gait (paper Eqs. 1-5), direction consensus (§IV-B) and
phase consensus (§IV-C, Alg. 1) as pure, batch-vectorised functions. ``module_node.shapes``
and ``module_node.sensing`` describe robots and what their sensors read.
"""
