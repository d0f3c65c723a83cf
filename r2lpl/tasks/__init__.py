"""r2lpl.tasks"""
