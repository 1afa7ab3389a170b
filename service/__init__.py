"""ZeroMQ request/reply service (``vpr-serve``) and its client. Never imports torch."""
