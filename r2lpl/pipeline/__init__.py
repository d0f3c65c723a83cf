"""r2lpl.pipeline"""
