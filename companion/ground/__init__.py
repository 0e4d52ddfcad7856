"""Ground side: the fleet viewer and the Zenoh router (`companion fleet`, `companion router`)."""
