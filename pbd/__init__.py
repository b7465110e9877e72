"""pbd: programming by demonstration for contact-rich assembly (Chen & Zelinsky).

Sub-packages: ``pbd.task`` (task geometry, contact model, clearance), ``pbd.sim``
(demonstration simulator), ``pbd.io`` (file formats at the product's edges).
"""

__version__ = "0.1.0"
