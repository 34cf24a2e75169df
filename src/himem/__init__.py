"""himem: Hierarchical Memory-Gated World Action Models (HiMem-WAM) for robotic manipulation.

Importing ``himem`` needs only the core dependencies; simulators, flow models and large planners
are imported lazily by the modules that use them.
"""

__version__ = "0.1.0"
