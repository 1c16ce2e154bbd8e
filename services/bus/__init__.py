"""The Zenoh protocol of a line: key expressions, message codec, the queryables' client, auth."""
