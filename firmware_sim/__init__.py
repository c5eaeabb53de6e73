"""firmware_sim: the emulated rig (backlash plant, drives, encoder).

It imports the plant physics and the protocol codec, never the controller: it
plays the hardware, and must not know what the controller will do.
"""
