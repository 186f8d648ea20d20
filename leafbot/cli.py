"""Leafbot cli"""
def main(): print("hi")
