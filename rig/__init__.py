"""rigcap's live system: daemon, device backends (depthai, sim), sync, the simulated world, the operator CLI."""

__version__ = "0.1.0"
