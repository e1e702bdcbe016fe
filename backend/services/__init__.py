"""Business logic as plain keyword-only functions taking a Session (routers and tasks call them).

Services flush but never commit: the caller (a request, a task) owns the transaction.
"""
