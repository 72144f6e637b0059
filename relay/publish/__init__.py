"""Publishing adapters: WebSocket (with the HTTP routes), TCP listeners, NATS."""
