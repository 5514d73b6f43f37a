"""A test-only arm driver, "linearm": a whole driver package of the shape every device has
(protocol, driver, probe, simulator), added to bento-lfd by one registry entry from the tests
(tests/daemon/devices/test_registry.py). Its wire protocol is a line of ASCII per request over a
Unix socket, small enough to read in one sitting."""
