"""MuJoCo worlds of the three Hi Robot domains, the scripted expert, task scoring, and the robot bridge node."""
