"""Study 2: traffic signs in 3D from stereo frames."""
