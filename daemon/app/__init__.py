"""The application around the daemon: the `bento-lfd` console script (`cli`, one module per
command in `commands`), the demo (`demo`, `synthetic`, `plots`, `progress`), the simulated rig
(`simulate_all`), EMG calibration (`calibrate_emg`) and the status display (`status_view`)."""
