
# python-can's udp_multicast between processes on one machine: its IPv4 group, and the
# port that keeps one emulated cell's bus apart from another's.
UDP_MULTICAST_GROUP = "239.74.163.2"
UDP_MULTICAST_PORT = 43113
