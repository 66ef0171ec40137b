"""drivelog.train"""
