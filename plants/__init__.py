"""What the arm is: parameters, the controller's model, linear test plants."""
