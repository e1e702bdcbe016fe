"""Thin HTTP routers: parse, authorize (dependencies), call a service, audit, answer."""
