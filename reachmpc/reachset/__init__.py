"""reachset"""
