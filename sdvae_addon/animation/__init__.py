"""Facial performances: expression-coefficient tracks read from capture files and turned into keyframes."""
