"""Physics of the true vehicle: integrator, rigid body, rotors."""
