"""r2lpl.storage"""
