"""The runtime of a flight: the station, its controller workers and processes, the
links to the simulators, the log sink."""
