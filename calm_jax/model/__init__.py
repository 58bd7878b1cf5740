"""Layer 4, the paper's pieces as pure JAX: perception (eq. 17-20), barriers, margins (eq. 7),
Lipschitz tables and envelopes (eq. 10-13), the supervisor (Definition 3), the nominal
controller, clearance metrics (eq. 21-22), certificates, status bits and the exact filter."""
