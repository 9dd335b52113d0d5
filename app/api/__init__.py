"""HTTP layer: routers (one module per resource under ``routes/``) and dependencies."""
