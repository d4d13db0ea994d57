"""HTTP routes, one module per resource; `server.app.create_app` mounts them under /api (and
`pages` at /, `ws` at /ws/*)."""
