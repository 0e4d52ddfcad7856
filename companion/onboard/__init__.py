"""What `companion run` is on the flight computer: the service, ground-station endpoint, parameters, configuration."""
