//! kinematics (being written)
