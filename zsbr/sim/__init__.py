"""Simulated offline datasets: scripted robosuite demos (successes and failures by design),
written in the robomimic HDF5 format, and frames rendered afterwards from the saved states."""
