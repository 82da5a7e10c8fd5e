"""User-facing applications: the command line, the web demo and the HTTP server."""
