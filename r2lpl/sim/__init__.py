"""r2lpl.sim"""
