"""The live twin: Zenoh subscriptions and publishers around the core, with its journal."""
