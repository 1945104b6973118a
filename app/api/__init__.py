"""HTTP layer: routers per resource, dependencies, upload limits."""
