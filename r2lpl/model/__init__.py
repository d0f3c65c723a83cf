"""r2lpl.model"""
