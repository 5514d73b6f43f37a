"""CANopen (CiA 301) and CiA 402 drive-profile codecs for a CAN-bus prosthesis arm."""
