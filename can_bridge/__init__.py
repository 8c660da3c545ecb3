"""The wire: CAN frames between the controller and the (stand-in) hardware."""
