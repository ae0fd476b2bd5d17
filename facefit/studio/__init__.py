"""The anthropometric modelling studio (`facefit studio`: sliders over the shape model in an Open3D
window) and the inspection viewer (`facefit view`). The logic (studio.state.StudioState) is plain
Python, independent of the window; the windows (studio.gui, studio.view) are thin layers over it."""
