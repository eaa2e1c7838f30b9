"""The simulated cell and the simulators that serve it over real transports."""
