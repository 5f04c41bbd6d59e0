//! Episode datasets on disk in LeRobot's v3 layout.
