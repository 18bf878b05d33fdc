"""Running a swarm: `skycell up`, the in-process and Zenoh swarms, the hub's and agents'
command-line fronts and the credentials a secure swarm needs."""
