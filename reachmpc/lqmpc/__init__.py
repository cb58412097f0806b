"""lqmpc"""
