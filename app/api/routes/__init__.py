"""Routers, one per resource: query, sites, admin, health, pages."""
