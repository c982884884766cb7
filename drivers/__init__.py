"""One module per device and wire format. No Qt, no fusion."""
